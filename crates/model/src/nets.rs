//! The five networks (`seed-code.md` §2, scaled by [`ModelConfig`]):
//! attention (ASOR-EA / TFA), VAE encoder (plain, task-conditioned for
//! ASOR-IA), generator, discriminator, and the LSTM-MDN motor network.
//! Layer names follow the authors' (`dc1`, `dc2_`, `g2`, …).

use candle_core::{D, Result, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use crate::config::ModelConfig;
use crate::layers::{Bn, Conv, Deconv, Lin, Ln, Lstm, LstmState, Mode, SLOPE, normalize, softplus};

/// Length of the shape + colour one-hot code.
pub const TASK13: usize = 13;
/// Length of the full task code: action (4) + shape (8) + colour (5).
pub const TASK17: usize = 17;
/// Outputs of the motor network: the authors' row `[gripper, joint1..joint6]`.
pub const MOTOR_OUT: usize = 7;
/// Object classes of the classifiers: 8 shapes + "none/fake" (class 0).
pub const SHAPE_CLASSES: usize = 9;
/// Colour classes: 5 colours + "none/fake" (class 0).
pub const COLOUR_CLASSES: usize = 6;
/// Channels of the task feature map ASOR-IA joins to the encoder.
pub const TASK_MAP_CHANNELS: usize = 7;

/// conv → BN → leaky ReLU.
struct Cbl {
    conv: Conv,
    bn: Bn,
}

impl Cbl {
    fn new(vb: VarBuilder, cin: usize, cout: usize, k: usize, s: usize, p: usize) -> Result<Cbl> {
        Ok(Cbl {
            conv: Conv::new(vb.pp("conv"), cin, cout, k, s, p, true)?,
            bn: Bn::new(vb.pp("bn"), cout, true)?,
        })
    }
    fn fwd(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        self.bn.fwd(&self.conv.fwd(x)?, mode, Some(SLOPE))
    }
}

/// The image trunk shared (as an architecture, not as weights) by the
/// attention network and the encoder: dc1, dc1_, dc2, dc2_ → dc2_p
/// residual, [task map for ASOR-IA], dc3, parallel dc3_ + dc3_p.
struct Trunk {
    dc1: Conv,
    dc1_: Conv,
    dc2: Cbl,
    dc2_: Cbl,
    dc2p: Cbl,
    task_map: Option<(Lin, Bn, usize)>,
    dc3: Cbl,
    dc3_: Cbl,
    dc3p: Cbl,
}

impl Trunk {
    fn new(vb: VarBuilder, cfg: &ModelConfig, task_in: bool) -> Result<Trunk> {
        let w = cfg.width;
        let side = cfg.size / 4;
        let task_map = if task_in {
            Some((
                Lin::new(
                    vb.pp("to_conv"),
                    TASK13,
                    TASK_MAP_CHANNELS * side * side,
                    true,
                )?,
                Bn::new(vb.pp("to_conv_bn"), TASK_MAP_CHANNELS, true)?,
                side,
            ))
        } else {
            None
        };
        let extra = if task_in { TASK_MAP_CHANNELS } else { 0 };
        Ok(Trunk {
            dc1: Conv::new(vb.pp("dc1"), 3, w, 3, 2, 1, true)?,
            dc1_: Conv::new(vb.pp("dc1_"), w, w, 3, 1, 1, true)?,
            dc2: Cbl::new(vb.pp("dc2"), w, 2 * w, 3, 2, 1)?,
            dc2_: Cbl::new(vb.pp("dc2_"), 2 * w, 2 * w, 3, 1, 1)?,
            dc2p: Cbl::new(vb.pp("dc2_p"), 2 * w, 2 * w, 3, 1, 1)?,
            task_map,
            dc3: Cbl::new(vb.pp("dc3"), 2 * w + extra, 4 * w, 3, 2, 1)?,
            dc3_: Cbl::new(vb.pp("dc3_"), 4 * w, 4 * w, 3, 1, 1)?,
            dc3p: Cbl::new(vb.pp("dc3_p"), 4 * w, 4 * w, 3, 1, 1)?,
        })
    }

    fn fwd(&self, x: &Tensor, task13: Option<&Tensor>, mode: Mode) -> Result<Tensor> {
        let h = self.dc1.fwd_act(x, SLOPE)?;
        let h = self.dc1_.fwd_act(&h, SLOPE)?;
        let h2 = self.dc2.fwd(&h, mode)?;
        let h2_ = self.dc2_.fwd(&h2, mode)?;
        let mut h = asor_kernels::add(&h2_, &self.dc2p.fwd(&h2_, mode)?)?;
        if let Some((lin, bn, side)) = &self.task_map {
            let Some(t) = task13 else {
                candle_core::bail!("this encoder needs the task code");
            };
            let n = t.dim(0)?;
            let m = lin.fwd(t)?.reshape((n, TASK_MAP_CHANNELS, *side, *side))?;
            let m = bn.fwd(&m, mode, Some(SLOPE))?;
            h = Tensor::cat(&[&h, &m], 1)?;
        }
        let h3 = self.dc3.fwd(&h, mode)?;
        self.dc3_.fwd(&h3, mode)? + self.dc3p.fwd(&h3, mode)?
    }
}

/// What the attention network returns.
#[derive(Clone)]
pub struct AttentionOut {
    /// The near-binary attention map `[n, a·a]` in [0, 1].
    pub mask: Tensor,
    /// Shape logits `[n, 9]` of the attention-pooled features.
    pub shape_logits: Tensor,
    /// Colour logits `[n, 6]`.
    pub colour_logits: Tensor,
}

/// How the gradient passes through the attention mask in training.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum MaskGrad {
    /// The exact gradient of `clip(100 · normalize(relu(sigmoid − t)), 0, 1)`
    /// (the authors'): zero in every closed or clipped cell.
    #[default]
    Exact,
    /// Straight-through: the forward mask as above, the backward as if the
    /// mask were `sigmoid(logit)`, so every cell gets the gradient of the
    /// classification, reconstruction and L1 terms.
    StraightThrough,
}

/// The attention network (`reduction_att.Encoder_text_tower`): image trunk,
/// task features added at the size/8 feature map, `relu(sigmoid − t)`
/// normalised and clipped, shape and colour classifiers on the
/// attention-weighted sum of features.
pub struct Attention {
    trunk: Trunk,
    dc4: Cbl,
    v0: Conv,
    v0_bn: Bn,
    v1: Conv,
    v1_bn: Bn,
    v2: Conv,
    t0: Lin,
    t0_bn: Bn,
    t1: Lin,
    mix_bn: Bn,
    mix: Conv,
    head: ClassHead,
    threshold: f64,
    local: Option<LocalClassifier>,
}

/// The attention's shape and colour classifier on pooled features: a
/// hidden layer (`fc_cls0`, batch norm, leaky ReLU) and the two heads.
struct ClassHead {
    cls0: Lin,
    cls_bn: Bn,
    fc5: Lin,
    fc6: Lin,
}

impl ClassHead {
    /// `fc_cls0`, `fc_cls0_bn`, `fc5`, `fc6` under `vb`, from `c_in` features.
    fn new(vb: &VarBuilder, c_in: usize, hidden: usize) -> Result<ClassHead> {
        Ok(ClassHead {
            cls0: Lin::new(vb.pp("fc_cls0"), c_in, hidden, false)?,
            cls_bn: Bn::new(vb.pp("fc_cls0_bn"), hidden, true)?,
            fc5: Lin::new(vb.pp("fc5"), hidden, SHAPE_CLASSES, true)?,
            fc6: Lin::new(vb.pp("fc6"), hidden, COLOUR_CLASSES, true)?,
        })
    }

    /// Shape and colour logits of the features `h` `[n, c, a, a]` pooled
    /// under `mask` `[n, a·a]`: their mask-weighted sum, or mean.
    fn pooled(
        &self,
        h: &Tensor,
        mask: &Tensor,
        mean: bool,
        mode: Mode,
    ) -> Result<(Tensor, Tensor)> {
        let (n, c, a, _) = h.dims4()?;
        let sum = h
            .reshape((n, c, a * a))?
            .matmul(&mask.unsqueeze(2)?)?
            .squeeze(2)?;
        let feat = if mean {
            sum.broadcast_div(&(mask.sum_keepdim(1)? + 1e-3)?)?
        } else {
            sum
        };
        let c = self.cls_bn.fwd(
            &asor_kernels::leaky_relu(&self.cls0.fwd(&feat)?, SLOPE)?,
            mode,
            None,
        )?;
        Ok((self.fc5.fwd(&c)?, self.fc6.fwd(&c)?))
    }
}

/// The attention classifier on local features ([`ModelConfig::local_classifier`]).
struct LocalClassifier {
    c1: Cbl,
    c2: Cbl,
    c3: Cbl,
    head: ClassHead,
    sum: bool,
}

impl LocalClassifier {
    fn new(vb: VarBuilder, cfg: &ModelConfig) -> Result<LocalClassifier> {
        let w = cfg.width;
        Ok(LocalClassifier {
            c1: Cbl::new(vb.pp("c1"), 3, 2 * w, 3, 2, 1)?,
            c2: Cbl::new(vb.pp("c2"), 2 * w, 4 * w, 3, 2, 1)?,
            c3: Cbl::new(vb.pp("c3"), 4 * w, 4 * w, 3, 2, 1)?,
            head: ClassHead::new(&vb, 4 * w, 4 * w)?,
            sum: cfg.local_sum_pooling,
        })
    }

    /// Logits of the mask-weighted mean (or sum) of the local features of `x`
    /// `[n, 3, s, s]` under `mask` `[n, a·a]` (a = s/8).
    fn fwd(&self, x: &Tensor, mask: &Tensor, mode: Mode) -> Result<(Tensor, Tensor)> {
        let h = self
            .c3
            .fwd(&self.c2.fwd(&self.c1.fwd(x, mode)?, mode)?, mode)?;
        self.head.pooled(&h, mask, !self.sum, mode)
    }
}

impl Attention {
    /// Builds the attention network for `cfg`.
    pub fn new(vb: VarBuilder, cfg: &ModelConfig) -> Result<Attention> {
        let w = cfg.width;
        let c4 = 8 * w;
        let dz = cfg.dz;
        Ok(Attention {
            trunk: Trunk::new(vb.pp("trunk"), cfg, false)?,
            dc4: Cbl::new(vb.pp("dc4"), 4 * w, c4, 3, 1, 1)?,
            v0: Conv::new(vb.pp("fc_video0"), c4, c4, 1, 1, 0, false)?,
            v0_bn: Bn::new(vb.pp("fc_video0_bn"), c4, false)?,
            v1: Conv::new(vb.pp("fc_video1"), c4, dz, 1, 1, 0, false)?,
            v1_bn: Bn::new(vb.pp("fc_video1_bn"), dz, false)?,
            v2: Conv::new(vb.pp("fc_video2"), dz, dz, 1, 1, 0, true)?,
            t0: Lin::new(vb.pp("fc_text0"), TASK13, dz, false)?,
            t0_bn: Bn::new(vb.pp("fc_text0_bn"), dz, true)?,
            t1: Lin::new(vb.pp("fc_text1"), dz, dz, true)?,
            mix_bn: Bn::new(vb.pp("mix_bn"), dz, false)?,
            mix: Conv::new(vb.pp("fc_mix0"), dz, 1, 1, 1, 0, true)?,
            head: ClassHead::new(&vb, c4, 4 * w)?,
            threshold: cfg.attention_threshold,
            local: if cfg.local_classifier {
                Some(LocalClassifier::new(vb.pp("local"), cfg)?)
            } else {
                None
            },
        })
    }

    /// Whether the classifier reads local features ([`ModelConfig::local_classifier`]).
    pub fn has_local_classifier(&self) -> bool {
        self.local.is_some()
    }

    /// The local-feature classifier's logits for the frames `x` `[n, 3, s, s]`
    /// under `mask` `[n, a·a]` (`None` without one).
    pub fn classify_local(
        &self,
        x: &Tensor,
        mask: &Tensor,
        mode: Mode,
    ) -> Result<Option<(Tensor, Tensor)>> {
        self.local
            .as_ref()
            .map(|l| l.fwd(x, mask, mode))
            .transpose()
    }

    /// Attention map and classifier logits for images `[n, 3, s, s]` and
    /// task codes `[n, 13]`.
    pub fn fwd(&self, x: &Tensor, task13: &Tensor, mode: Mode) -> Result<AttentionOut> {
        self.fwd_with(x, task13, mode, MaskGrad::Exact)
    }

    /// [`Attention::fwd`] with a choice of the mask's gradient (training
    /// only: the forward values are the same either way).
    pub fn fwd_with(
        &self,
        x: &Tensor,
        task13: &Tensor,
        mode: Mode,
        grad: MaskGrad,
    ) -> Result<AttentionOut> {
        let h4 = self.dc4.fwd(&self.trunk.fwd(x, None, mode)?, mode)?;
        let (n, _, a, _) = h4.dims4()?;
        let f = self.v0_bn.fwd(&self.v0.fwd(&h4)?, mode, Some(SLOPE))?;
        let f = self.v1_bn.fwd(&self.v1.fwd(&f)?, mode, Some(SLOPE))?;
        let f3 = self.v2.fwd(&f)?;
        let s = self.t0_bn.fwd(&self.t0.fwd(task13)?, mode, Some(SLOPE))?;
        let s2 = self.t1.fwd(&s)?.unsqueeze(2)?.unsqueeze(3)?;
        let m3 = asor_kernels::tanh(&self.mix_bn.fwd(&f3.broadcast_add(&s2)?, mode, None)?)?;
        let logit = self.mix.fwd(&m3)?.reshape((n, a * a))?;
        let p = candle_nn::ops::sigmoid(&logit)?;
        let hard =
            (normalize(&(p.clone() - self.threshold)?.relu()?)? * 100.0)?.clamp(0f32, 1f32)?;
        let mask = match grad {
            MaskGrad::Exact => hard,
            // Forward: the near-binary mask; backward: sigmoid's gradient
            // everywhere, so a closed (or clipped) cell can still open.
            MaskGrad::StraightThrough => (hard.detach() + (&p - p.detach())?)?,
        };
        let (shape_logits, colour_logits) = self.pooled_logits(&h4, &mask, mode)?;
        Ok(AttentionOut {
            mask,
            shape_logits,
            colour_logits,
        })
    }

    /// The classifier on the features `h4` `[n, c, a, a]` pooled under `mask` `[n, a·a]`.
    fn pooled_logits(&self, h4: &Tensor, mask: &Tensor, mode: Mode) -> Result<(Tensor, Tensor)> {
        self.head.pooled(h4, mask, false, mode)
    }

    /// Classifier logits from the *masked frame* `[n, 3, s, s]` (a second
    /// pass of the same trunk), pooled under `mask`: the classifier sees only
    /// the pixels the mask lets through, so it cannot name an object the
    /// mask hides (with the full frame's features, every cell's receptive
    /// field covers the whole 64² image).
    pub fn classify_masked(
        &self,
        masked: &Tensor,
        mask: &Tensor,
        mode: Mode,
    ) -> Result<(Tensor, Tensor)> {
        let h4 = self.dc4.fwd(&self.trunk.fwd(masked, None, mode)?, mode)?;
        self.pooled_logits(&h4, mask, mode)
    }
}

/// What the encoder returns.
pub struct Encoded {
    /// The sampled latent `mean + exp(log_std) · noise`.
    pub z: Tensor,
    /// The mean `[n, dz]`.
    pub mean: Tensor,
    /// The log standard deviation `[n, dz]` (tanh-bounded, as the code).
    pub log_std: Tensor,
}

/// The VAE encoder (`tower.Encoder`; with the task map for ASOR-IA).
pub struct Encoder {
    trunk: Trunk,
    dc4: Cbl,
    mean: Lin,
    var: Lin,
}

impl Encoder {
    /// Builds the encoder for `cfg` (task-conditioned for ASOR-IA).
    pub fn new(vb: VarBuilder, cfg: &ModelConfig) -> Result<Encoder> {
        let w = cfg.width;
        let side = cfg.size / 16;
        let flat = 8 * w * side * side;
        Ok(Encoder {
            trunk: Trunk::new(vb.pp("trunk"), cfg, cfg.method.task_in_encoder())?,
            dc4: Cbl::new(vb.pp("dc4"), 4 * w, 8 * w, 3, 2, 1)?,
            mean: Lin::new(vb.pp("mean"), flat, cfg.dz, true)?,
            var: Lin::new(vb.pp("var"), flat, cfg.dz, true)?,
        })
    }

    /// Encodes `[n, 3, s, s]`; `noise` `[n, dz]` (zeros for the mean).
    /// The authors' `var` output is a log standard deviation in the
    /// sampling and a log variance in the KL; here it is a log standard
    /// deviation in both (fixed on purpose, `seed-code.md` §7.5).
    pub fn fwd(
        &self,
        x: &Tensor,
        task13: Option<&Tensor>,
        noise: &Tensor,
        mode: Mode,
    ) -> Result<Encoded> {
        let h = self
            .dc4
            .fwd(&self.trunk.fwd(x, task13, mode)?, mode)?
            .flatten_from(1)?;
        let mean = self.mean.fwd(&h)?;
        let log_std = self.var.fwd(&h)?.tanh()?;
        let z = (&mean + (log_std.exp()? * noise)?)?;
        Ok(Encoded { z, mean, log_std })
    }
}

/// deconv → BN → ReLU.
struct Dbr {
    d: Deconv,
    bn: Bn,
}

impl Dbr {
    fn new(vb: VarBuilder, cin: usize, cout: usize, k: usize, s: usize, p: usize) -> Result<Dbr> {
        Ok(Dbr {
            d: Deconv::new(vb.pp("deconv"), cin, cout, k, s, p)?,
            bn: Bn::new(vb.pp("bn"), cout, true)?,
        })
    }
    fn fwd(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        self.bn.fwd(&self.d.fwd(x)?, mode, Some(0.0))
    }
}

/// The generator (`reduction_att.Generator`): L2-normalised z → linear →
/// BN/ReLU → k2 s2 upsamplings with k3 residual blocks → tanh; 6 channels
/// (frame, masked frame) with explicit attention, else 3.
pub struct Generator {
    g1: Lin,
    g1_bn: Bn,
    ups: Vec<Dbr>,
    res: Vec<Dbr>,
    g4_: Dbr,
    g5: Deconv,
    width: usize,
    side: usize,
}

impl Generator {
    /// Builds the generator for `cfg`.
    pub fn new(vb: VarBuilder, cfg: &ModelConfig) -> Result<Generator> {
        let w = cfg.width;
        let side = cfg.size / 16;
        let ch = [8 * w, 4 * w, 2 * w, w];
        let mut ups = Vec::new();
        let mut res = Vec::new();
        for i in 0..3 {
            ups.push(Dbr::new(
                vb.pp(format!("g{}", i + 2)),
                ch[i],
                ch[i + 1],
                2,
                2,
                0,
            )?);
        }
        for i in 0..2 {
            for suffix in ["_", "_p"] {
                res.push(Dbr::new(
                    vb.pp(format!("g{}{suffix}", i + 2)),
                    ch[i + 1],
                    ch[i + 1],
                    3,
                    1,
                    1,
                )?);
            }
        }
        Ok(Generator {
            g1: Lin::new(vb.pp("g1"), cfg.dz, 8 * w * side * side, true)?,
            g1_bn: Bn::new(vb.pp("g1_bn"), 8 * w * side * side, true)?,
            ups,
            res,
            g4_: Dbr::new(vb.pp("g4_"), w, w, 3, 1, 1)?,
            g5: Deconv::new(vb.pp("g5"), w, cfg.gen_channels(), 2, 2, 0)?,
            width: w,
            side,
        })
    }

    /// Images `[n, channels, s, s]` in [-1, 1] from latents `[n, dz]`.
    pub fn fwd(&self, z: &Tensor, mode: Mode) -> Result<Tensor> {
        let n = z.dim(0)?;
        let h = self
            .g1_bn
            .fwd(&self.g1.fwd(&normalize(z)?)?, mode, Some(0.0))?;
        let mut h = h.reshape((n, 8 * self.width, self.side, self.side))?;
        for i in 0..2 {
            h = self.ups[i].fwd(&h, mode)?;
            h = asor_kernels::add(&h, &self.res[2 * i].fwd(&h, mode)?)?;
            h = asor_kernels::add(&h, &self.res[2 * i + 1].fwd(&h, mode)?)?;
        }
        let h = self.ups[2].fwd(&h, mode)?;
        let h = self.g4_.fwd(&h, mode)?;
        self.g5.fwd_tanh(&h)
    }
}

/// What the discriminator returns.
pub struct Judged {
    /// Shape logits `[n, 9]` (class 0 = fake).
    pub shape_logits: Tensor,
    /// Colour logits `[n, 6]` (class 0 = fake).
    pub colour_logits: Tensor,
    /// The feature-matching layer (dc3's output).
    pub features: Tensor,
}

/// The discriminator (`reduction_att.Discriminator`): |s|+1 and |c|+1
/// heads and the dc3 feature-matching layer.
pub struct Discriminator {
    dc1: Conv,
    dc2: Cbl,
    dc2_: Cbl,
    dc2p: Cbl,
    dc3: Cbl,
    dc3_: Cbl,
    dc3p: Cbl,
    dc4: Cbl,
    dc5: Lin,
    dc6: Lin,
}

impl Discriminator {
    /// Builds the discriminator for `cfg`.
    pub fn new(vb: VarBuilder, cfg: &ModelConfig) -> Result<Discriminator> {
        let w = cfg.width;
        let side = cfg.size / 16;
        let flat = 8 * w * side * side;
        Ok(Discriminator {
            dc1: Conv::new(vb.pp("dc1"), 3, w, 4, 2, 1, true)?,
            dc2: Cbl::new(vb.pp("dc2"), w, 2 * w, 4, 2, 1)?,
            dc2_: Cbl::new(vb.pp("dc2_"), 2 * w, 2 * w, 3, 1, 1)?,
            dc2p: Cbl::new(vb.pp("dc2_p"), 2 * w, 2 * w, 3, 1, 1)?,
            dc3: Cbl::new(vb.pp("dc3"), 2 * w, 4 * w, 4, 2, 1)?,
            dc3_: Cbl::new(vb.pp("dc3_"), 4 * w, 4 * w, 3, 1, 1)?,
            dc3p: Cbl::new(vb.pp("dc3_p"), 4 * w, 4 * w, 3, 1, 1)?,
            dc4: Cbl::new(vb.pp("dc4"), 4 * w, 8 * w, 4, 2, 1)?,
            dc5: Lin::new(vb.pp("dc5"), flat, SHAPE_CLASSES, true)?,
            dc6: Lin::new(vb.pp("dc6"), flat, COLOUR_CLASSES, true)?,
        })
    }

    /// Judges 3-channel images `[n, 3, s, s]`.
    pub fn fwd(&self, x: &Tensor, mode: Mode) -> Result<Judged> {
        let h = self.dc1.fwd_act(x, SLOPE)?;
        let h = self.dc2.fwd(&h, mode)?;
        let h = asor_kernels::add(&h, &self.dc2_.fwd(&h, mode)?)?;
        let h = asor_kernels::add(&h, &self.dc2p.fwd(&h, mode)?)?;
        let h3 = self.dc3.fwd(&h, mode)?;
        let h = asor_kernels::add(&h3, &self.dc3_.fwd(&h3, mode)?)?;
        let h = asor_kernels::add(&h, &self.dc3p.fwd(&h, mode)?)?;
        let h = self.dc4.fwd(&h, mode)?.flatten_from(1)?;
        Ok(Judged {
            shape_logits: self.dc5.fwd(&h)?,
            colour_logits: self.dc6.fwd(&h)?,
            features: h3,
        })
    }
}

/// The mixture density over the next command.
pub struct Mixture {
    /// Means `[b, 7, K]`.
    pub mu: Tensor,
    /// One isotropic standard deviation per component `[b, K]`.
    pub sigma: Tensor,
    /// Log mixing weights `[b, K]`.
    pub log_pi: Tensor,
}

impl Mixture {
    /// Negative log-likelihood of `y` `[b, 7]`, averaged over the batch,
    /// with the correct Gaussian normaliser (7/2)·log(2πσ²) (the authors
    /// wrote log(2πσ), `seed-code.md` §2.5; fixed on purpose).
    pub fn nll(&self, y: &Tensor) -> Result<Tensor> {
        self.nll_rows(y)?.mean_all()
    }

    /// Per-row negative log-likelihood `[b]`.
    pub fn nll_rows(&self, y: &Tensor) -> Result<Tensor> {
        let d2 = self.mu.broadcast_sub(&y.unsqueeze(2)?)?.sqr()?.sum(1)?; // [b, K]
        let two_pi = 2.0 * std::f64::consts::PI;
        let var = self.sigma.sqr()?;
        let ll = ((d2 * -0.5)?.div(&var)? + &self.log_pi)?;
        let ll = (ll - ((var * two_pi)?.log()? * (MOTOR_OUT as f64 / 2.0))?)?;
        ll.log_sum_exp(D::Minus1)?.neg()
    }

    /// The mixture's spread `[b]`: the root mean square over the 7 outputs
    /// of its standard deviation, `sqrt(Σ_k π_k (σ_k² + mean_d (μ_kd − μ̄_d)²))`
    /// with `μ̄ = Σ_k π_k μ_k` (the within- and between-component variance).
    pub fn spread(&self) -> Result<Tensor> {
        let pi = self.log_pi.exp()?; // [b, K]
        let mean = self.mu.broadcast_mul(&pi.unsqueeze(1)?)?.sum(2)?; // [b, 7]
        let between = self.mu.broadcast_sub(&mean.unsqueeze(2)?)?.sqr()?.mean(1)?; // [b, K]
        let var = (self.sigma.sqr()? + between)?;
        (var * pi)?.sum(1)?.sqrt()
    }

    /// The authors' deterministic readout: the mean of the most probable
    /// component, `[b, 7]`.
    pub fn mode_mean(&self) -> Result<Tensor> {
        let k = self.log_pi.argmax(D::Minus1)?; // [b]
        let (b, o, kk) = self.mu.dims3()?;
        let idx = k
            .unsqueeze(1)?
            .unsqueeze(2)?
            .broadcast_as((b, o, 1))?
            .contiguous()?;
        let _ = kk;
        self.mu.gather(&idx, 2)?.squeeze(2)
    }
}

/// The motor network (`nf_mdn_rnn.RobotController`): 3 layer-normed LSTMs
/// with the input skipped into layers 2 and 3, all hidden states to an
/// MDN with one isotropic σ per component.
pub struct Motor {
    ln: [Ln; 3],
    l: [Lstm; 3],
    mu: Lin,
    sigma: Lin,
    mixing: Lin,
    mixtures: usize,
}

/// The motor network's recurrent state.
#[derive(Clone)]
pub struct MotorState(pub [LstmState; 3]);

impl Motor {
    /// Builds the motor network for `cfg` (input: task 17 + z).
    pub fn new(vb: VarBuilder, cfg: &ModelConfig) -> Result<Motor> {
        let inp = TASK17 + cfg.dz;
        let hd = cfg.hidden;
        let k = cfg.mixtures;
        Ok(Motor {
            ln: [
                Ln::new(vb.pp("ln1_"), inp)?,
                Ln::new(vb.pp("ln2_"), inp + hd)?,
                Ln::new(vb.pp("ln3_"), inp + hd)?,
            ],
            l: [
                Lstm::new(vb.pp("l1_"), inp, hd)?,
                Lstm::new(vb.pp("l2_"), inp + hd, hd)?,
                Lstm::new(vb.pp("l3_"), inp + hd, hd)?,
            ],
            mu: Lin::new(vb.pp("mu_"), 3 * hd, MOTOR_OUT * k, true)?,
            sigma: Lin::new(vb.pp("sigma_"), 3 * hd, k, true)?,
            mixing: Lin::new(vb.pp("mixing_"), 3 * hd, k, true)?,
            mixtures: k,
        })
    }

    /// A zero state for a batch of `b`.
    pub fn zero_state(&self, b: usize, dev: &candle_core::Device) -> Result<MotorState> {
        Ok(MotorState([
            self.l[0].zero_state(b, dev)?,
            self.l[1].zero_state(b, dev)?,
            self.l[2].zero_state(b, dev)?,
        ]))
    }

    /// One step: `task17` `[b, 17]`, `z` `[b, dz]` → the mixture over the
    /// next command, advancing `state`.
    pub fn step(&self, task17: &Tensor, z: &Tensor, state: &mut MotorState) -> Result<Mixture> {
        let b = z.dim(0)?;
        let x = Tensor::cat(&[task17, z], 1)?;
        let s = &mut state.0;
        s[0] = self.l[0].step(&self.ln[0].fwd(&x)?, &s[0])?;
        let x1 = self.ln[1].fwd(&Tensor::cat(&[&x, &s[0].0], 1)?)?;
        s[1] = self.l[1].step(&x1, &s[1])?;
        let x2 = self.ln[2].fwd(&Tensor::cat(&[&x, &s[1].0], 1)?)?;
        s[2] = self.l[2].step(&x2, &s[2])?;
        let fh = Tensor::cat(&[&s[0].0, &s[1].0, &s[2].0], 1)?;
        let mu = self.mu.fwd(&fh)?.reshape((b, MOTOR_OUT, self.mixtures))?;
        let sigma = (softplus(&self.sigma.fwd(&fh)?)? + 1e-4)?;
        let logits = self.mixing.fwd(&fh)?;
        let log_pi = logits.broadcast_sub(&logits.log_sum_exp(D::Minus1)?.unsqueeze(1)?)?;
        Ok(Mixture { mu, sigma, log_pi })
    }
}
