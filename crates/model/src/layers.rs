//! Building blocks: convolutions on `asor-kernels` (fast on the CPU,
//! candle's own ops elsewhere), batch norm with running statistics,
//! layer norm and LSTM cells that pass gradients, and the small helpers
//! the losses need.

use asor_kernels::{Conv2d, ConvCfg, ConvTranspose2d, batch_norm_act_stats};
use candle_core::{D, DType, Device, Module, Result, Tensor};
use candle_nn::{Init, Linear, VarBuilder};

/// Chainer's leaky-ReLU slope, used everywhere.
pub const SLOPE: f64 = 0.2;
/// Chainer's batch-norm epsilon.
pub const BN_EPS: f64 = 2e-5;
/// Weight of the new batch statistics in the running averages
/// (Chainer's decay 0.9).
pub const BN_MOMENTUM: f64 = 0.1;
/// Standard deviation of the authors' `initialW=Normal(0.02)`.
pub const INIT_STD: f64 = 0.02;

/// Whether a forward pass trains (batch statistics, running averages
/// updated) or infers (running averages).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// Training: batch statistics, running averages updated.
    Train,
    /// Batch statistics, running averages left as they are: for the extra
    /// passes a training step makes over frames the network never sees at
    /// run time (the masked frames of the classifier, the negatives), so
    /// the averages stay those of the run-time input.
    Batch,
    /// Inference: running statistics, any batch size.
    Eval,
}

fn normal_init() -> Init {
    Init::Randn {
        mean: 0.0,
        stdev: INIT_STD,
    }
}

/// A 2-D convolution (weights `[out, in, k, k]`, candle_nn names).
pub struct Conv(Conv2d);

impl Conv {
    /// A convolution with Normal(0.02) weights and (optionally) a zero bias.
    pub fn new(
        vb: VarBuilder,
        cin: usize,
        cout: usize,
        k: usize,
        stride: usize,
        pad: usize,
        bias: bool,
    ) -> Result<Conv> {
        let w = vb.get_with_hints((cout, cin, k, k), "weight", normal_init())?;
        let b = if bias {
            Some(vb.get_with_hints(cout, "bias", Init::Const(0.0))?)
        } else {
            None
        };
        Ok(Conv(Conv2d::from_parts(w, b, ConvCfg::new(pad, stride))))
    }

    /// The convolution.
    pub fn fwd(&self, x: &Tensor) -> Result<Tensor> {
        self.0.forward(x)
    }

    /// The convolution followed by a leaky ReLU of `slope` (fused).
    pub fn fwd_act(&self, x: &Tensor, slope: f64) -> Result<Tensor> {
        self.0.forward_act(x, slope)
    }
}

/// A transposed convolution (weights `[in, out, k, k]`).
pub struct Deconv(ConvTranspose2d);

impl Deconv {
    /// A transposed convolution with Normal(0.02) weights and a zero bias.
    pub fn new(
        vb: VarBuilder,
        cin: usize,
        cout: usize,
        k: usize,
        stride: usize,
        pad: usize,
    ) -> Result<Deconv> {
        let w = vb.get_with_hints((cin, cout, k, k), "weight", normal_init())?;
        let b = vb.get_with_hints(cout, "bias", Init::Const(0.0))?;
        Ok(Deconv(ConvTranspose2d::from_parts(
            w,
            Some(b),
            ConvCfg::new(pad, stride),
        )))
    }

    /// The transposed convolution.
    pub fn fwd(&self, x: &Tensor) -> Result<Tensor> {
        self.0.forward(x)
    }

    /// The transposed convolution followed by tanh (fused).
    pub fn fwd_tanh(&self, x: &Tensor) -> Result<Tensor> {
        self.0.forward_tanh(x)
    }
}

/// A linear layer with Normal(0.02) weights.
pub struct Lin(Linear);

impl Lin {
    /// `i` → `o`, with or without a zero-initialised bias.
    pub fn new(vb: VarBuilder, i: usize, o: usize, bias: bool) -> Result<Lin> {
        let w = vb.get_with_hints((o, i), "weight", normal_init())?;
        let b = if bias {
            Some(vb.get_with_hints(o, "bias", Init::Const(0.0))?)
        } else {
            None
        };
        Ok(Lin(Linear::new(w, b)))
    }

    /// `x · Wᵀ + b` over the last dimension.
    pub fn fwd(&self, x: &Tensor) -> Result<Tensor> {
        self.0.forward(x)
    }
}

/// Batch normalisation over the channels of `[n, c, h, w]` or the
/// features of `[n, c]`, with learned beta, optionally gamma (the authors'
/// `use_gamma=False` layers learn only beta), and running statistics kept
/// as `running_mean` / `running_var` beside the weights.
pub struct Bn {
    gamma: Tensor,
    beta: Tensor,
    running_mean: Tensor,
    running_var: Tensor,
}

impl Bn {
    /// A batch norm over `c` channels.
    pub fn new(vb: VarBuilder, c: usize, use_gamma: bool) -> Result<Bn> {
        let gamma = if use_gamma {
            vb.get_with_hints(c, "gamma", Init::Const(1.0))?
        } else {
            Tensor::ones(c, DType::F32, vb.device())?
        };
        Ok(Bn {
            gamma,
            beta: vb.get_with_hints(c, "beta", Init::Const(0.0))?,
            running_mean: vb.get_with_hints(c, "running_mean", Init::Const(0.0))?,
            running_var: vb.get_with_hints(c, "running_var", Init::Const(1.0))?,
        })
    }

    /// Normalises `x`, then applies a leaky ReLU of `slope` if given (0 =
    /// ReLU). In training mode the running statistics move toward the
    /// batch's (unbiased variance, as Chainer).
    pub fn fwd(&self, x: &Tensor, mode: Mode, act: Option<f64>) -> Result<Tensor> {
        match mode {
            Mode::Train | Mode::Batch => {
                let (y, batch) = batch_norm_act_stats(x, &self.gamma, &self.beta, BN_EPS, act)?;
                if mode == Mode::Train {
                    match batch {
                        Some(b) => self.update_running_from(&b)?,
                        None => self.update_running(x)?,
                    }
                }
                Ok(y)
            }
            Mode::Eval => {
                let shape = stat_shape(x)?;
                let scale = (self.gamma.clone() / (&self.running_var + BN_EPS)?.sqrt()?)?;
                let shift = (&self.beta - (&self.running_mean * &scale)?)?;
                let y = x
                    .broadcast_mul(&scale.reshape(shape.clone())?)?
                    .broadcast_add(&shift.reshape(shape)?)?;
                match act {
                    Some(s) => asor_kernels::leaky_relu(&y, s),
                    None => Ok(y),
                }
            }
        }
    }

    /// The running averages moved toward the statistics the fused batch
    /// norm computed anyway (unbiased variance, as in `update_running`).
    fn update_running_from(&self, b: &asor_kernels::BatchStats) -> Result<()> {
        if b.count < 2 {
            return Ok(());
        }
        let dev = self.beta.device();
        let c = b.mean.len();
        let unbias = b.count as f32 / (b.count - 1) as f32;
        let mean = Tensor::from_slice(&b.mean, c, dev)?;
        let var = Tensor::from_vec(b.var.iter().map(|v| v * unbias).collect::<Vec<_>>(), c, dev)?;
        self.blend_running(mean, var)
    }

    /// `running ← (1 − momentum) · running + momentum · batch`.
    fn blend_running(&self, mean: Tensor, var: Tensor) -> Result<()> {
        let m = BN_MOMENTUM;
        let new_mean = ((&self.running_mean * (1.0 - m))? + (mean * m)?)?;
        let new_var = ((&self.running_var * (1.0 - m))? + (var * m)?)?;
        self.running_mean.slice_set(&new_mean, 0, 0)?;
        self.running_var.slice_set(&new_var, 0, 0)?;
        Ok(())
    }

    fn update_running(&self, x: &Tensor) -> Result<()> {
        let x = x.detach();
        let c = self.beta.dim(0)?;
        // [c, rest]: channels first.
        let flat = if x.rank() == 4 {
            x.transpose(0, 1)?.contiguous()?.reshape((c, ()))?
        } else {
            x.t()?.contiguous()?
        };
        let count = flat.dim(1)?;
        if count < 2 {
            return Ok(());
        }
        let mean = flat.mean(1)?;
        let var = (flat.broadcast_sub(&mean.unsqueeze(1)?)?.sqr()?.sum(1)? / (count - 1) as f64)?;
        self.blend_running(mean, var)
    }
}

fn stat_shape(x: &Tensor) -> Result<Vec<usize>> {
    let c = x.dim(1)?;
    Ok(match x.rank() {
        4 => vec![1, c, 1, 1],
        2 => vec![1, c],
        r => candle_core::bail!("batch norm of a rank-{r} tensor"),
    })
}

/// Layer normalisation over the last dimension (eps 1e-6, Chainer's),
/// written out because candle_nn's `LayerNorm` passes no gradient.
pub struct Ln {
    gamma: Tensor,
    beta: Tensor,
}

impl Ln {
    /// A layer norm over `d` features.
    pub fn new(vb: VarBuilder, d: usize) -> Result<Ln> {
        Ok(Ln {
            gamma: vb.get_with_hints(d, "gamma", Init::Const(1.0))?,
            beta: vb.get_with_hints(d, "beta", Init::Const(0.0))?,
        })
    }

    /// Normalises each row of `[n, d]`.
    pub fn fwd(&self, x: &Tensor) -> Result<Tensor> {
        let mean = x.mean_keepdim(D::Minus1)?;
        let xc = x.broadcast_sub(&mean)?;
        let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
        xc.broadcast_div(&(var + 1e-6)?.sqrt()?)?
            .broadcast_mul(&self.gamma)?
            .broadcast_add(&self.beta)
    }
}

/// An LSTM cell as Chainer's `L.LSTM`: `upward` Linear with bias,
/// `lateral` without; gates (a, i, f, o); forget-gate bias 1.
pub struct Lstm {
    up: Lin,
    lat: Lin,
    hidden: usize,
}

/// `(h, c)` of one LSTM.
pub type LstmState = (Tensor, Tensor);

impl Lstm {
    /// An LSTM from `i` inputs to `hidden` units.
    pub fn new(vb: VarBuilder, i: usize, hidden: usize) -> Result<Lstm> {
        let w = vb
            .pp("up")
            .get_with_hints((4 * hidden, i), "weight", normal_init())?;
        let mut bias = vec![0f32; 4 * hidden];
        bias[2 * hidden..3 * hidden].fill(1.0);
        let b = vb
            .pp("up")
            .get_with_hints(4 * hidden, "bias", Init::Const(0.0))?;
        // Forget-gate bias 1 on a fresh variable (a loaded one keeps its value).
        if b.sum_all()?.to_scalar::<f32>()? == 0.0 && b.device().is_cpu() {
            b.slice_set(&Tensor::from_vec(bias, 4 * hidden, b.device())?, 0, 0)?;
        }
        Ok(Lstm {
            up: Lin(Linear::new(w, Some(b))),
            lat: Lin::new(vb.pp("lat"), hidden, 4 * hidden, false)?,
            hidden,
        })
    }

    /// A zero state for a batch of `b`.
    pub fn zero_state(&self, b: usize, dev: &Device) -> Result<LstmState> {
        let z = Tensor::zeros((b, self.hidden), DType::F32, dev)?;
        Ok((z.clone(), z))
    }

    /// One step.
    pub fn step(&self, x: &Tensor, (h, c): &LstmState) -> Result<LstmState> {
        let gates = (self.up.fwd(x)? + self.lat.fwd(h)?)?;
        let hd = self.hidden;
        let a = gates.narrow(1, 0, hd)?.tanh()?;
        let i = candle_nn::ops::sigmoid(&gates.narrow(1, hd, hd)?)?;
        let f = candle_nn::ops::sigmoid(&gates.narrow(1, 2 * hd, hd)?)?;
        let o = candle_nn::ops::sigmoid(&gates.narrow(1, 3 * hd, hd)?)?;
        let c = ((a * i)? + (f * c)?)?;
        let h = (o * c.tanh()?)?;
        Ok((h, c))
    }
}

/// Mean squared error over all elements (fused on the CPU).
pub fn mse(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    asor_kernels::mse(a, b)
}

/// Mean softmax cross-entropy of `[n, k]` logits against `u32` labels
/// `[n]` (written out: candle_nn's softmax passes no gradient).
pub fn cross_entropy(logits: &Tensor, labels: &Tensor) -> Result<Tensor> {
    let lse = logits.log_sum_exp(D::Minus1)?;
    let picked = logits.gather(&labels.unsqueeze(1)?, 1)?.squeeze(1)?;
    (lse - picked)?.mean_all()
}

/// Chainer's `F.normalize`: each row divided by (‖row‖₂ + 1e-5). The norm
/// is taken as √(Σx² + 1e-12) so an all-zero row (a fully closed attention
/// map) has a finite gradient instead of NaN.
pub fn normalize(x: &Tensor) -> Result<Tensor> {
    let n = ((x.sqr()?.sum_keepdim(D::Minus1)? + 1e-12)?.sqrt()? + 1e-5)?;
    x.broadcast_div(&n)
}

/// Softplus, written stably: max(x, 0) + log(1 + exp(−|x|)).
pub fn softplus(x: &Tensor) -> Result<Tensor> {
    x.relu()? + (x.abs()?.neg()?.exp()? + 1.0)?.log()?
}

/// Bilinear interpolation matrix `[out, inp]` with Chainer's sample
/// positions (`align_corners=True`).
pub fn interp_matrix(inp: usize, out: usize, dev: &Device) -> Result<Tensor> {
    let mut m = vec![0f32; out * inp];
    for o in 0..out {
        let pos = if out > 1 {
            o as f64 * (inp - 1) as f64 / (out - 1) as f64
        } else {
            0.0
        };
        let i0 = (pos.floor() as usize).min(inp - 1);
        let i1 = (i0 + 1).min(inp - 1);
        let t = (pos - i0 as f64) as f32;
        m[o * inp + i0] += 1.0 - t;
        m[o * inp + i1] += t;
    }
    Tensor::from_vec(m, (out, inp), dev)
}

/// Bilinear resize of `[n, h, w]` maps to `[n, oh, ow]` (`F.resize_images`),
/// as `R_h · x · R_wᵀ`, which candle differentiates.
pub fn resize(x: &Tensor, oh: usize, ow: usize) -> Result<Tensor> {
    let (n, h, w) = x.dims3()?;
    let rh = interp_matrix(h, oh, x.device())?
        .unsqueeze(0)?
        .broadcast_as((n, oh, h))?
        .contiguous()?;
    let rw = interp_matrix(w, ow, x.device())?
        .t()?
        .unsqueeze(0)?
        .broadcast_as((n, w, ow))?
        .contiguous()?;
    rh.matmul(&x.contiguous()?)?.matmul(&rw)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_nn::VarMap;

    #[test]
    fn resize_keeps_constants_and_corners() {
        let dev = Device::Cpu;
        let x = Tensor::from_vec(vec![1f32, 2., 3., 4.], (1, 2, 2), &dev).unwrap();
        let y = resize(&x, 4, 4).unwrap();
        let v: Vec<Vec<f32>> = y.squeeze(0).unwrap().to_vec2().unwrap();
        assert_eq!(v[0][0], 1.0);
        assert_eq!(v[0][3], 2.0);
        assert_eq!(v[3][0], 3.0);
        assert_eq!(v[3][3], 4.0);
        assert!((v[0][1] - (1.0 + 1.0 / 3.0)).abs() < 1e-6);
    }

    #[test]
    fn batch_norm_running_stats_move_and_eval_uses_them() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
        let bn = Bn::new(vb.pp("bn"), 2, true).unwrap();
        // [n=2, c=2, h=2, w=1]: channel 0 holds 4 and 6, channel 1 holds -2 and -4.
        let x = Tensor::from_vec(
            vec![4f32, 6., -2., -4., 4., 6., -2., -4.],
            (2, 2, 2, 1),
            &dev,
        )
        .unwrap();
        for _ in 0..200 {
            bn.fwd(&x, Mode::Train, None).unwrap();
        }
        let data = vm.data().lock().unwrap();
        let rm: Vec<f32> = data["bn.running_mean"].as_tensor().to_vec1().unwrap();
        drop(data);
        let means: Vec<f32> = x
            .transpose(0, 1)
            .unwrap()
            .flatten_from(1)
            .unwrap()
            .mean(1)
            .unwrap()
            .to_vec1()
            .unwrap();
        for (a, b) in rm.iter().zip(&means) {
            assert!((a - b).abs() < 1e-3, "{rm:?} vs {means:?}");
        }
        // In eval mode a constant input at the running mean maps to beta (0).
        let probe = Tensor::from_vec(means.clone(), (1, 2, 1, 1), &dev).unwrap();
        let y: Vec<f32> = bn
            .fwd(&probe, Mode::Eval, None)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        for v in y {
            assert!(v.abs() < 1e-3, "{v}");
        }
    }

    #[test]
    fn batch_mode_normalises_like_training_and_leaves_the_averages() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
        let bn = Bn::new(vb.pp("bn"), 2, true).unwrap();
        let x = Tensor::from_vec(
            vec![4f32, 6., -2., -4., 1., 9., -3., 5.],
            (2, 2, 2, 1),
            &dev,
        )
        .unwrap();
        let running = |vm: &VarMap| -> Vec<f32> {
            let data = vm.data().lock().unwrap();
            let mut v: Vec<f32> = data["bn.running_mean"].as_tensor().to_vec1().unwrap();
            v.extend(data["bn.running_var"].as_tensor().to_vec1::<f32>().unwrap());
            v
        };
        let before = running(&vm);
        let yb: Vec<f32> = bn
            .fwd(&x, Mode::Batch, Some(SLOPE))
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert_eq!(running(&vm), before, "Mode::Batch moved the averages");
        let yt: Vec<f32> = bn
            .fwd(&x, Mode::Train, Some(SLOPE))
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert_eq!(yb, yt, "the same batch statistics");
        assert_ne!(running(&vm), before, "Mode::Train moves them");
    }

    #[test]
    fn cross_entropy_matches_hand_value() {
        let dev = Device::Cpu;
        let logits = Tensor::from_vec(vec![0f32, 0., (3f32).ln()], (1, 3), &dev).unwrap();
        let labels = Tensor::from_vec(vec![2u32], 1, &dev).unwrap();
        let ce: f32 = cross_entropy(&logits, &labels)
            .unwrap()
            .to_scalar()
            .unwrap();
        // p = 3 / 5.
        assert!((ce - (5f32 / 3.0).ln()).abs() < 1e-6);
    }

    #[test]
    fn lstm_forget_bias_is_one() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
        let _ = Lstm::new(vb.pp("l"), 3, 4).unwrap();
        let b: Vec<f32> = vm.data().lock().unwrap()["l.up.bias"]
            .as_tensor()
            .to_vec1()
            .unwrap();
        assert_eq!(&b[8..12], &[1.0; 4]);
        assert_eq!(&b[0..8], &[0.0; 8]);
    }
}
